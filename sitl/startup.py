"""Start-up of ``python -m sitl`` shared by the UDP simulator (sitl/__main__.py) and the PX4
link (sitl/px4_cli.py): the inputs both read from the parsed flags, and the ``--tlog`` writer.
Here rather than in ``__main__``, which ``python -m sitl`` runs under another module name."""

from __future__ import annotations

import argparse
from typing import Any


class StartupError(Exception):
    """A bad flag or file found at start-up: ``message`` is the one line for stderr, ``code``
    the exit status (2 for flags and files, 1 for a link that cannot be opened)."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.message = message
        self.code = code


def load_start_inputs(args: argparse.Namespace) -> tuple[Any, Any]:
    """The instance check, the vehicle and the scenario environment, shared by the UDP
    simulator and ``--px4``: ``(vehicle, environment or None)``; raises `StartupError`."""
    from sitl.vehicle import VehicleError, default_vehicle, load_vehicle

    if not 0 <= args.instance <= 254:
        raise StartupError(f"--instance must be 0..254, got {args.instance}")
    try:
        vehicle = default_vehicle() if args.vehicle is None else load_vehicle(args.vehicle)
    except (VehicleError, OSError) as exc:
        raise StartupError(f"--vehicle: {exc}") from None
    environment = None
    if args.scenario is not None:
        from sitl.disturbance import ScenarioError
        from sitl.process import load_environment

        try:
            environment = load_environment(args.scenario, seed=args.seed)
        except ScenarioError as exc:
            raise StartupError(f"--scenario: {exc}") from None
    return vehicle, environment


def open_tlog(args: argparse.Namespace, lockstep: bool, sim_time_s: Any) -> Any:
    """The ``--tlog`` writer, opened, or None: in lockstep (unless ``--tlog-wall-clock``)
    stamped with the run's start plus the simulated time ``sim_time_s()`` (s), as the flight
    controller's tlog (DESIGN.md); raises `StartupError`."""
    if args.tlog is None:
        return None
    from protocol.tlog import SimClock, TlogWriter

    clock = SimClock(sim_time_s) if lockstep and not args.tlog_wall_clock else None
    try:
        return TlogWriter(args.tlog, clock_us=clock).open()
    except OSError as exc:
        raise StartupError(f"--tlog: cannot open {args.tlog}: {exc.strerror or exc}") from None
