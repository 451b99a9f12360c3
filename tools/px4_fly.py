"""The launcher's PX4 path: ``bash scripts/fly.sh --px4 BUILD_DIR``.

Starts PX4 v1.16.1 SITL headless (``bin/px4 -d -i N -w WORKDIR BUILD/etc``, its working
directory under the run's log folder, so parameters, dataman and PX4's own .ulg logs stay with
the run), our simulator on PX4's simulator link (``python -m sitl --px4``, TCP 4560+N, in
lockstep) or PX4's own SIH model (``--px4-model sihsim_quadx``), and flies the scenario through
PX4 with the offboard driver (tools/px4_offboard.py); the tlog is the driver's (everything PX4
sent on its API link) and the step table is the launcher's.

Errors, each one message and an exit code: BUILD_DIR missing or not a PX4 SITL build (2), the
instance's ports already taken (2), PX4 or the simulator exiting (3), no PX4 heartbeat or no
simulator connection within the timeout (4).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent

from tools.procs import free_udp_port, spawn  # noqa: E402

EXIT_OK, EXIT_NOT_SETTLED, EXIT_USAGE, EXIT_CHILD, EXIT_TIMEOUT, EXIT_INTERRUPTED = (
    0, 1, 2, 3, 4, 130,
)

PX4_OUR_SIM_MODEL = "none_iris"
"""PX4_SIM_MODEL for our simulator: airframe 10016, simulator_mavlink waiting on TCP 4560+i."""


def build_problem(build_dir: Path) -> str | None:
    """Why ``build_dir`` is not a PX4 SITL build (None: it is one)."""
    if not build_dir.exists():
        return f"{build_dir} does not exist (build PX4 SITL first: docs/PX4_SITL.md)"
    if not build_dir.is_dir():
        return f"{build_dir} is not a directory"
    px4 = build_dir / "bin" / "px4"
    if not px4.is_file() or not os.access(px4, os.X_OK):
        return (f"{build_dir} is not a PX4 SITL build: no executable bin/px4 (expected e.g. "
                "PX4-Autopilot/build/px4_sitl_default)")
    if not (build_dir / "etc" / "init.d-posix" / "rcS").is_file():
        return f"{build_dir} is not a PX4 SITL build: no etc/init.d-posix/rcS"
    return None


def ports_in_use(instance: int) -> list[str]:
    """PX4's fixed ports of ``instance`` that something holds now (a PX4 of that instance, or
    another run). Not 14540+N: that is the offboard client's (a MAVSDK may listen there before
    PX4 starts; the driver says so itself when it cannot bind it)."""
    busy = []
    for port, kind in ((18570 + instance, socket.SOCK_DGRAM), (14580 + instance, socket.SOCK_DGRAM),
                       (4560 + instance, socket.SOCK_STREAM)):
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1" if kind == socket.SOCK_STREAM else "0.0.0.0", port))
            except OSError:
                busy.append(f"{'TCP' if kind == socket.SOCK_STREAM else 'UDP'} {port}")
    return busy


def thrust_converter(vehicle: Any, thr_mdl_fac: float = 0.0) -> Callable[[float], float]:
    """Scenario collective (fraction of the maximum total thrust) -> PX4's normalized thrust on
    ``vehicle``'s motor model (``omega = w_idle + (w_max - w_idle) u``, ``T ~ omega^2``) through
    ``THR_MDL_FAC``'s curve: the chain's ``collective_command``, so both fly the same rotor
    speeds."""
    from fc.control.px4.chain import collective_command
    from fc.params.table import AttitudeParams

    base = AttitudeParams()
    params = _replace(base, omega_idle=float(vehicle.omega_idle),
                      omega_max=float(vehicle.omega_max),
                      px4_thr_mdl_fac=float(thr_mdl_fac))

    def convert(fraction: float) -> float:
        return collective_command(params, fraction)

    return convert


def _replace(obj: Any, **kw: float) -> Any:
    import dataclasses

    return dataclasses.replace(obj, **kw)


def hover_fraction(vehicle: Any) -> float:
    """Hover thrust as a fraction of the maximum total thrust."""
    t_max = len(vehicle.rotor_positions) * vehicle.k_f * vehicle.omega_max ** 2
    return float(vehicle.mass) * 9.80665 / t_max


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The launcher's PX4 options (sitl_launch.py adds them)."""
    g = p.add_argument_group("PX4 SITL as the flight controller (docs/PX4_SITL.md)")
    g.add_argument("--px4", type=Path, default=None, metavar="BUILD_DIR",
                   help="fly PX4 v1.16.1 SITL instead of our flight controller: BUILD_DIR is "
                   "its build (e.g. PX4-Autopilot/build/px4_sitl_default)")
    g.add_argument("--px4-model", default=PX4_OUR_SIM_MODEL, metavar="MODEL",
                   help="PX4_SIM_MODEL (default %(default)s: our simulator on TCP 4560+N; "
                   "sihsim_quadx: PX4's own SIH quadrotor, no simulator of ours)")
    g.add_argument("--px4-gate", action="store_true",
                   help="a scenario: send every setpoint and command while the simulation is "
                   "held (the simulator's simulation-time gate, a 20-ms grid of simulated time) "
                   "instead of streaming on the wall clock; steps start on the grid, the run "
                   "is about 2x slower, PX4 itself is still not deterministic (docs/PX4_SITL.md)")
    g.add_argument("--px4-timeout", type=float, default=60.0, metavar="S",
                   help="wall s for PX4 to connect and arm (default %(default)g)")


RATE_PARAMS = ("MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX")


class _Side:
    """A child process of ours (the simulator, ``python ARGV``) with its output in a file."""

    def __init__(self, name: str, argv: list[str], out: Path) -> None:
        self.name = name
        self.argv = argv
        self.out = out
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> _Side:
        self.proc = spawn(self.argv, self.out)
        return self

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def tail(self, n: int = 12) -> list[str]:
        try:
            return self.out.read_text(errors="replace").splitlines()[-n:]
        except OSError:
            return []

    def stop(self, timeout: float = 5.0) -> None:
        p = self.proc
        if p is None or p.poll() is not None:
            return
        try:
            os.killpg(p.pid, signal.SIGTERM)
        except ProcessLookupError:
            return
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _thr_mdl_fac(vehicle: Any) -> float:
    from sitl.px4_params import thrust_model_factor

    return round(thrust_model_factor(vehicle), 4)  # as px4_params gives it to PX4


def sim_argv(args: argparse.Namespace, instance: int, build: Path, tlog: Path) -> list[str]:
    """Our simulator on PX4's link (``python -m sitl --px4``, sitl/px4_cli.py), lockstep;
    its own tlog (what it sent PX4: the truth) beside PX4's working files."""
    argv = ["-m", "sitl", "--px4", "--instance", str(instance),
            "--seed", str(args.seed), "--px4-build", str(build), "--tlog", str(tlog),
            "--px4-connect-timeout", str(args.px4_timeout)]
    if args.gcs:
        argv.append("--px4-realtime")  # people fly it: PX4's clock at the wall's pace
    if args.free_flight:
        argv += ["--altitude", str(args.altitude or 0.0)]
    else:
        argv.append("--stand")
    if args.vehicle:
        argv += ["--vehicle", args.vehicle]
    if args.disturbance:
        argv += ["--scenario", str(args.disturbance)]
    return argv


def run(args: argparse.Namespace, scenario: Any) -> int:
    """``sitl_launch.py --px4 BUILD_DIR``: the whole PX4 run; an exit code."""
    from protocol.tlog import new_log_path
    from sitl.vehicle import VehicleError, default_vehicle, load_vehicle
    from tools.px4_offboard import DriverOptions, OffboardDriver, OffboardError

    def say(text: str) -> None:
        print(f"sitl_launch: {text}", file=sys.stderr, flush=True)

    build = Path(args.px4)
    if (why := build_problem(build)) is not None:
        say(f"--px4: {why}")
        return EXIT_USAGE
    sih = args.px4_model.startswith("sihsim")
    unsupported = [flag for flag, on in (
        ("--can", args.can not in ("auto", "none")), ("--actuators", args.actuators != "mavlink"),
        ("--attitude-source", args.attitude_source != "truth"), ("--fast", args.fast),
        ("--realtime/--speed", bool(args.realtime) or args.speed != 1.0),
    ) if on]
    if unsupported:
        say(f"--px4: {', '.join(unsupported)} not available with PX4 (PX4 flies on its own "
            "sensors and outputs; see docs/PX4_SITL.md)")
        return EXIT_USAGE
    if args.gcs and args.view is not None:
        say("--px4 --gcs --view: not yet (the view follows the tlog, which PX4's ground-station "
            "links do not write); fly a scenario with --view, or replay a run's tlog with "
            "tools/analyze_log.py LOG --view")
        return EXIT_USAGE
    if sih and args.free_flight is False and not args.gcs:
        say("--px4-model sihsim_*: PX4's SIH has no test stand; add --free-flight")
        return EXIT_USAGE
    n = args.instance if args.instance is not None else 0
    if not 0 <= n <= 9:
        say(f"--px4: instance must be 0..9 (PX4's offboard port 14540+N), got {n}")
        return EXIT_USAGE
    if busy := ports_in_use(n):
        say(f"--px4: instance {n}'s ports are in use ({', '.join(busy)}): a PX4 or a run of "
            "that instance is up; stop it or pick another with -i N")
        return EXIT_USAGE
    try:
        veh = load_vehicle(args.vehicle) if args.vehicle else default_vehicle()
    except (VehicleError, OSError) as exc:
        say(str(exc))
        return EXIT_USAGE
    try:
        args.log_dir.mkdir(parents=True, exist_ok=True)
        tlog = new_log_path(args.log_dir, f"px4_i{n}" if n else "px4")
        workdir = tlog.with_suffix(".px4")
        workdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        say(f"cannot create the log directory: {exc}")
        return EXIT_USAGE

    interrupted = threading.Event()

    def on_signal(_sig: int, _frame: object) -> None:
        interrupted.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    sim_tlog = workdir / "sitl.tlog"
    gate = free_udp_port() if args.px4_gate and not (sih or args.gcs) else None
    sim = None if sih else _Side("sitl", sim_argv(args, n, build, sim_tlog) + (
        ["--px4-gate", str(gate), "--px4-gate-at", "0.004"] if gate is not None else []),
        workdir / "sitl.out")
    from sitl.px4_process import Px4Sitl

    param_env: dict[str, str] = {}
    if not sih:
        from sitl.px4_params import Px4ParamError, px4_param_env, px4_params

        try:
            param_env = px4_param_env({**px4_params(veh), **flight_params()})
        except Px4ParamError as exc:
            say(f"--px4: {exc}")
            return EXIT_USAGE
    px4 = Px4Sitl(build, instance=n, workdir=workdir, param_env=param_env,
                  model=args.px4_model)

    def alive() -> str | None:
        code = px4.proc.poll() if px4.proc is not None else None
        if code is not None:
            return f"PX4 exited with {code}: " + " | ".join(_px4_tail(px4))
        if sim is not None and sim.poll() is not None:
            return f"the simulator exited with {sim.poll()}: " + " | ".join(sim.tail(6))
        return None

    view = None
    if args.view is not None and not args.gcs:
        from tools.sitl_launch import _start_view_and_progress

        try:
            view, _progress = _start_view_and_progress(args, scenario, tlog)
        except OSError as exc:
            say(str(exc))
            return EXIT_USAGE
        if view is not None and args.view_wait > 0:
            say(f"the flight starts when the page is open (at most {args.view_wait:g} s)")
            view.page_polled.wait(args.view_wait)
    started = time.monotonic()
    try:
        if sim is not None:
            sim.start()
        px4.start()
        say(f"PX4 instance {n} ({args.px4_model}) in {workdir}; "
            + ("PX4's SIH simulates" if sih else f"simulator on TCP {4560 + n}"))
        if args.gcs:
            say(f"ground stations: QGroundControl on UDP 14550 (from {18570 + n}), MAVSDK on "
                f"udpin://127.0.0.1:{14540 + n} (PX4's own links). Ctrl-C stops.")
            while not interrupted.wait(0.2):
                if (why := alive()) is not None:
                    say(why)
                    return EXIT_CHILD
                if args.duration and time.monotonic() - started > args.duration:
                    break
            return EXIT_OK
        hover = hover_fraction(veh)
        convert = thrust_converter(veh, 0.0 if sih else _thr_mdl_fac(veh))
        opt = DriverOptions(
            instance=n, connect_timeout_s=args.px4_timeout, hover_thrust=convert(hover),
            thrust_of=convert, takeoff_m=(args.altitude or 10.0) if args.free_flight else 0.0,
            progress=None if args.no_progress else say, stop=interrupted.is_set, alive=alive,
            gate_port=gate,
        )
        try:
            summary = OffboardDriver(scenario, tlog, opt).run()
        except OffboardError as exc:
            say(str(exc))
            return exc.code
        except OSError as exc:
            say(str(exc))
            return EXIT_USAGE
    finally:
        px4.stop()
        if sim is not None:
            sim.stop()
        if view is not None:
            view.stop()
    from tools.sitl_launch import report

    if sim is not None:
        try:
            n_truth = merge_truth(tlog, sim_tlog, summary.base_us)
        except (OSError, ValueError) as exc:
            say(f"the simulator's truth is not in the tlog ({exc}); the table is on PX4's "
                "estimate")
        else:
            if n_truth == 0:
                say("the simulator logged no HIL_STATE_QUATERNION; the table is on PX4's "
                    "estimate")
    say(f"flown in {summary.wall_s:.1f} s wall; PX4's own log under {workdir}")
    return report(tlog, f"{scenario.name} (PX4 v1.16.1)", time.monotonic() - started,
                  args.json, args.vehicle, [], "none", rate_max_dps=_rate_max(tlog),
                  fc_params=False)


def _px4_tail(px4: Any, n: int = 6) -> list[str]:
    try:
        return [ln for ln in Path(px4.log_path).read_text(errors="replace").splitlines()
                if ln][-n:]
    except OSError:
        return []


def _rate_max(tlog: Path) -> float:
    """The rate limit for the bound: the largest of PX4's MC_*RATE_MAX as it reported them
    (220 deg/s by default; the largest, so the bound stays one no controller can beat)."""
    try:
        from analysis.flightlog import load_flight

        p = load_flight(tlog).params or {}
    except Exception:  # the analysis reports a bad log itself
        p = {}
    vals = [p[k] for k in RATE_PARAMS if k in p and math.isfinite(p[k])]
    return max(vals) if vals else 220.0


def flight_params() -> dict[str, float]:
    """PX4 parameters for flying scenarios in our simulator, beside the vehicle's own
    (sitl/px4_params.py); each is PX4's advice or a setting a user of such tests makes:

    - ``COM_OF_LOSS_T`` 5 s (PX4's default 1 s): the offboard driver streams its setpoints on
      the wall clock, PX4 times their loss on its own, which in lockstep runs 5-13x faster:
      a 0.1-s pause of the driver on a loaded machine is over 1 s on PX4's clock, and PX4
      falls into its offboard-loss failsafe mid-scenario. PX4's simulation guide gives the same
      advice for COM_DL_LOSS_T: scale the timeout with the speed factor.
    - ``FD_FAIL_R`` and ``FD_FAIL_P`` 0 (PX4's defaults 60 deg): the scenarios tilt past 60 deg
      on purpose (roll 60 + yaw 90, roll and pitch up to 180 on the stand); PX4's failure
      detector would call each an attitude failure (a failsafe in flight, a lockdown right
      after take-off). 0 disables the check, as for acrobatic flight.
    """
    return {"COM_OF_LOSS_T": 5.0, "FD_FAIL_R": 0, "FD_FAIL_P": 0}


def merge_truth(tlog: Path, sim_tlog: Path, base_us: int) -> int:
    """Put the simulator's HIL_STATE_QUATERNION (the ground truth it sent PX4, its own tlog)
    into the driver's ``tlog``, stamped on PX4's clock (``base_us + time_usec``; in lockstep
    PX4's clock is the simulator's), records in stamp order; returns how many. The analysis
    then judges the steps on the truth and keeps PX4's ATTITUDE_QUATERNION as its estimate
    (analysis/flightlog.py, as for our estimator path)."""
    from pymavlink.dialects.v20 import common as mavlink

    from protocol.tlog import TlogError, TlogWriter, iter_tlog_packets

    if not sim_tlog.exists():
        return 0
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    truth: list[tuple[int, bytes]] = []
    try:
        for _t, pkt in iter_tlog_packets(sim_tlog):
            msgs = parser.parse_buffer(pkt) or []
            for m in msgs:
                if m.get_type() == "HIL_STATE_QUATERNION":
                    truth.append((base_us + int(m.time_usec), pkt))
        if not truth:
            return 0
        records = list(iter_tlog_packets(tlog)) + truth
    except TlogError as exc:
        raise ValueError(str(exc)) from None
    records.sort(key=lambda r: r[0])
    tmp = tlog.with_suffix(".merging")
    with TlogWriter(tmp) as w:
        for t_us, pkt in records:
            w.write(pkt, t_us)
    tmp.replace(tlog)
    return len(truth)
