#!/usr/bin/env python3
"""Attitude step-response analysis of MAVLink telemetry logs (.tlog), and CAN ESC logs.

    python tools/analyze_log.py LOG [LOG ...] [--json] [--csv FILE] [--plots DIR] [--html FILE]

For every change of ATTITUDE_TARGET: step angle, rise time (10-90 %), settling time (2 deg and
5 %), overshoot, final and RMS error, the largest deviation from the great circle, peak body
rates, motor saturation time, and the time-optimal settling bound from the vehicle's torque and
rate limits (settling time as a ratio to it). Two or more logs are compared side by side.
python-can logs (.asc, .blf; or --can FILE) get a DroneCAN ESC summary instead.

Exit codes: 0 ok; 1 an analysis problem (a log lacks a message the analysis needs, or cannot
be decoded); 2 usage error, or a missing, empty or unreadable file.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, TextIO

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

EXIT_OK, EXIT_ANALYSIS, EXIT_USAGE = 0, 1, 2
PROG = "analyze_log"


class Progress:
    """A one-line progress bar on a stream (stderr); a no-op when disabled."""

    def __init__(self, stream: TextIO, enabled: bool, label: str) -> None:
        self.stream = stream
        self.enabled = enabled
        self.label = label
        self._last = -1.0
        self._shown = False

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if total > 0 and done < total and now - self._last < 0.1:
            return
        self._last = now
        if total > 0:
            frac = min(max(done / total, 0.0), 1.0)
            bar = "#" * int(30 * frac)
            text = f"\r{self.label} [{bar:<30}] {100 * frac:5.1f}% of {total / 1e6:.1f} MB"
        else:
            text = f"\r{self.label} {done} frames"
        self.stream.write(text)
        self.stream.flush()
        self._shown = True

    def done(self) -> None:
        if self.enabled and self._shown:
            self.stream.write("\n")
            self.stream.flush()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description=(
            "Attitude step-response analysis of .tlog files (ATTITUDE_QUATERNION or ATTITUDE, "
            "and ATTITUDE_TARGET; motor outputs from HIL_ACTUATOR_CONTROLS or "
            "SERVO_OUTPUT_RAW when present). Works on logs written by our flight controller, "
            "MAVProxy or QGroundControl. Several logs are compared side by side. python-can "
            "logs (.asc/.blf) get a DroneCAN ESC summary."
        ),
        epilog="Exit codes: 0 ok; 1 analysis problem (missing messages); 2 usage error or a "
        "missing, empty or unreadable file.",
    )
    p.add_argument("logs", nargs="*", metavar="LOG", type=Path,
                   help=".tlog files (a .asc/.blf file is read as a CAN log)")
    p.add_argument("--can", action="append", default=[], type=Path, metavar="FILE",
                   help="a python-can log (.asc, .blf) of the CAN bus: summary of the DroneCAN "
                        "ESC commands and status (repeatable)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object on stdout (instead of the table)")
    p.add_argument("--csv", type=Path, metavar="FILE", help="write one CSV row per step")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write PNG plots to DIR")
    p.add_argument("--html", type=Path, metavar="FILE",
                   help="write one self-contained HTML report (table and embedded plots)")
    p.add_argument("--export", type=Path, metavar="FILE",
                   help="write one time-aligned table of the (first) tlog: attitude, target, "
                        "rates, rate setpoint, motors, torque, estimator error; FILE.csv or "
                        "FILE.parquet (pyarrow), parameters kept")
    p.add_argument("--view", nargs="?", type=int, const=0, default=None, metavar="PORT",
                   help="replay the (first) tlog in the live view's page with a time slider, "
                        "on http://127.0.0.1:PORT/ (default: a free port), until Ctrl-C")
    p.add_argument("--vehicle", metavar="FILE",
                   help="vehicle TOML (or a name in sitl/vehicles) for the time-optimal bound "
                        "(default: the vehicle the log records, else the Iris-class one)")
    p.add_argument("--rate-max-dps", type=float, default=None, metavar="DPS",
                   help="body-rate limit for the bound, deg/s (default: the flight "
                        "controller's ATT_RATE_MAX default; 0 = no limit)")
    p.add_argument("--min-step-deg", type=float, default=0.5, metavar="DEG",
                   help="target changes smaller than this are not steps (default %(default)g)")
    p.add_argument("--component", type=int, default=None, metavar="ID",
                   help="take ATTITUDE_QUATERNION from this component (default: the "
                        "simulator's 51 when present, else the largest stream)")
    p.add_argument("--label", action="append", default=[], metavar="NAME",
                   help="name of each log in the comparison (repeatable, in order)")
    p.add_argument("--progress", action="store_true",
                   help="show a progress bar even when stderr is not a terminal")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    return p


def _labels(paths: list[Path], given: list[str]) -> list[str]:
    names = [p.stem for p in paths]
    labels = []
    for i, p in enumerate(paths):
        if i < len(given):
            labels.append(given[i])
        elif names.count(p.stem) > 1 or len(p.stem) > 24:
            labels.append(f"log{i + 1}")
        else:
            labels.append(p.stem)
    return labels


def _err(msg: str) -> None:
    print(f"{PROG}: {msg}", file=sys.stderr)


def _load_vehicle(spec: str | None) -> Any:
    from sitl.vehicle import default_vehicle, load_vehicle

    if spec is None:
        return default_vehicle()
    path = Path(spec)
    if not path.exists() and not spec.endswith(".toml"):
        path = ROOT / "sitl" / "vehicles" / f"{spec}.toml"
    return load_vehicle(path)


def run(args: argparse.Namespace) -> int:
    from analysis.canlog import (
        CanLogError,
        can_summary_dict,
        format_can_summary,
        is_can_log,
        load_can_log,
    )
    from analysis.flightlog import SIM_COMPONENT_ID, FlightLogError, load_flight
    from analysis.report import (
        analyze,
        format_report,
        make_plots,
        to_json_obj,
        write_csv,
        write_html,
    )
    from protocol.tlog import TlogError
    from sitl.vehicle import VehicleError

    tlogs = [p for p in args.logs if not is_can_log(p)]
    can_paths = [p for p in args.logs if is_can_log(p)] + list(args.can)
    if not tlogs and not can_paths:
        _err("error: give at least one LOG (a .tlog, or a CAN log with --can); see --help")
        return EXIT_USAGE
    if args.min_step_deg < 0 or not math.isfinite(args.min_step_deg):
        _err("error: --min-step-deg must be >= 0")
        return EXIT_USAGE
    try:
        vehicle = _load_vehicle(args.vehicle)
    except (VehicleError, OSError) as exc:
        _err(f"error: --vehicle: {exc}")
        return EXIT_USAGE
    if args.rate_max_dps is None:
        from fc.params.table import default_params

        rate_max = math.radians(default_params().rate_max_dps)
    elif args.rate_max_dps < 0 or math.isnan(args.rate_max_dps):
        _err("error: --rate-max-dps must be >= 0 (0: no limit)")
        return EXIT_USAGE
    else:
        rate_max = math.radians(args.rate_max_dps) if args.rate_max_dps > 0 else math.inf

    show = (sys.stderr.isatty() or args.progress) and not args.quiet
    from analysis.estimation import estimator_error

    code = EXIT_OK
    analyses = []
    estimators: list[tuple[str, Any]] = []
    labels = _labels(tlogs, args.label)
    prefer = SIM_COMPONENT_ID if args.component is None else args.component
    for path, label in zip(tlogs, labels, strict=True):
        bar = Progress(sys.stderr, show, path.name)
        try:
            flight = load_flight(path, bar, prefer_component=prefer)
        except TlogError as exc:
            bar.done()
            _err(f"error: {exc}")
            code = max(code, EXIT_USAGE)
            continue
        except FlightLogError as exc:
            bar.done()
            _err(f"cannot analyse: {exc}")
            code = max(code, EXIT_ANALYSIS)
            continue
        bar.done()
        veh, rmax = vehicle, rate_max
        if args.vehicle is None or args.rate_max_dps is None:
            # the flight's record (fc/start.py): the vehicle that flew and its ATT_RATE_MAX
            from analysis.flight_record import RecordError, read_flight_record, vehicle_for

            record = read_flight_record(path)
            try:
                if args.vehicle is None and record.vehicle is not None:
                    veh = _load_vehicle(str(vehicle_for(record.vehicle)))
            except (RecordError, VehicleError) as exc:
                _err(f"cannot analyse {path}: {exc}")
                code = max(code, EXIT_ANALYSIS)
                continue
            if args.rate_max_dps is None and "ATT_RATE_MAX" in record.params:
                rmax = math.radians(record.params["ATT_RATE_MAX"])
        analyses.append(
            analyze(flight, label, vehicle=veh, rate_max_rad_s=rmax,
                    min_step_deg=args.min_step_deg)
        )
        est = estimator_error(flight)  # the estimator path: its estimate against the truth
        if est is not None:
            estimators.append((label, est))
    can_logs = []
    for path in can_paths:
        bar = Progress(sys.stderr, show, path.name)
        try:
            can_logs.append(load_can_log(path, bar))
        except CanLogError as exc:
            bar.done()
            _err(f"error: {exc}")
            code = max(code, EXIT_USAGE if not path.is_file() or not path.stat().st_size
                       else EXIT_ANALYSIS)
            continue
        bar.done()

    can_texts = [format_can_summary(c) for c in can_logs]
    if args.json:
        obj = to_json_obj(analyses, can=[can_summary_dict(c) for c in can_logs])
        if estimators:
            obj["estimator"] = {label: e.as_dict() for label, e in estimators}
        print(json.dumps(obj, indent=1, allow_nan=False))
    else:
        if analyses:
            print(format_report(analyses))
        for label, e in estimators:
            print(f"\n[{label}] {e.text()}")
        for text in can_texts:
            print()
            print(text)
    written: list[Path] = []
    try:
        if args.csv:
            write_csv(analyses, args.csv)
            written.append(args.csv)
        images: list[Path] = []
        if args.plots:
            images = make_plots(analyses, args.plots, can_logs)
            written += images
        if args.html:
            if not images and (analyses or can_logs):
                with tempfile.TemporaryDirectory() as tmp:
                    imgs = make_plots(analyses, tmp, can_logs)
                    write_html(analyses, args.html, imgs, can_texts)
            else:
                write_html(analyses, args.html, images, can_texts)
            written.append(args.html)
        if args.export:
            from analysis.export import ExportError, write_table

            if not analyses:
                _err("error: --export needs a tlog that could be analysed")
                return max(code, EXIT_ANALYSIS)
            try:
                written += write_table(analyses[0].flight, args.export)
            except ExportError as exc:
                _err(f"error: {exc}")
                return EXIT_USAGE
    except OSError as exc:
        _err(f"error: cannot write the output: {exc}")
        return EXIT_USAGE
    if written:
        # on stderr with --json, so stdout stays one JSON object
        out = sys.stderr if args.json else sys.stdout
        print("\nwrote:", file=out)
        for w in written:
            print(f"  {w}", file=out)
    if args.view is not None:
        if not tlogs:
            _err("error: --view needs a tlog")
            return EXIT_USAGE
        return max(code, _replay(tlogs[0], args.view))
    return code


def _replay(tlog: Path, port: int) -> int:
    """Serve the view's page replaying ``tlog`` until Ctrl-C."""
    from view.server import ViewError, ViewServer, serve_until_interrupted

    try:
        server = ViewServer(tlog, follow=False, port=port).start()
    except ViewError as exc:
        _err(f"error: --view: {exc}")
        return EXIT_USAGE
    print(f"{PROG}: replaying {tlog.name} on {server.url} (time slider; Ctrl-C stops)",
          file=sys.stderr, flush=True)
    try:
        serve_until_interrupted()
    except KeyboardInterrupt:
        print(f"{PROG}: view closed", file=sys.stderr)
    finally:
        server.stop()
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return run(args)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # stdout closed early (e.g. `| head`): not an error of the analysis
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_OK
    except Exception as exc:  # never a traceback: say what went wrong
        _err(f"internal error while analysing: {type(exc).__name__}: {exc}")
        return EXIT_ANALYSIS


if __name__ == "__main__":
    sys.exit(main())
