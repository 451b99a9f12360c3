#!/usr/bin/env python3
"""Run a Monte Carlo campaign of attitude steps (spec: docs/CAMPAIGNS.md).

    .venv/bin/python tools/campaign.py scenarios/campaigns/iris.toml --out runs/iris
    .venv/bin/python tools/campaign.py SPEC --engine dask [--address tcp://HOST:8786] --out DIR
    .venv/bin/python tools/campaign.py SPEC --engine ray [--address HOST:6379] --out DIR

Writes DIR/results.parquet (one row per run and grid point), DIR/summary.json and
DIR/report.html; DIR/chunks/ holds each finished chunk, so rerunning the same command resumes.
Exit status: 0 done, 2 a bad spec or option, 1 an engine failure.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from analysis.campaign import SpecError, load_spec  # noqa: E402
from analysis.campaign_engine import ENGINES, EngineError, Progress, run_campaign  # noqa: E402


def _hms(s: float | None) -> str:
    if s is None:
        return "--:--"
    s = int(round(s))
    if s >= 3600:
        return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"
    return f"{s // 60}:{s % 60:02d}"


class Bar:
    """A one-line progress bar with an ETA on stderr (redrawn at most every 0.2 s)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self._last = 0.0

    def __call__(self, p: Progress) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < 0.2 and p.chunks_done < p.chunks_total:
            return
        self._last = now
        frac = p.runs_done / p.runs_total if p.runs_total else 1.0
        fill = int(30 * frac)
        rate = p.runs_flown / p.elapsed_s if p.elapsed_s > 0 else 0.0
        sys.stderr.write(
            f"\r[{'#' * fill}{'.' * (30 - fill)}] {p.runs_done}/{p.runs_total} runs "
            f"({p.chunks_done}/{p.chunks_total} chunks, {p.skipped} resumed) "
            f"{rate:.0f} runs/s, elapsed {_hms(p.elapsed_s)}, ETA {_hms(p.eta_s)} "
        )
        if p.chunks_done == p.chunks_total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("spec", help="campaign spec (TOML)")
    ap.add_argument("--engine", choices=ENGINES, default="local",
                    help="local processes (default), Dask distributed or Ray")
    ap.add_argument("--address", help="Dask scheduler / Ray cluster address (default: local)")
    ap.add_argument("--workers", type=int, help="worker processes / CPUs (default: usable CPUs)")
    ap.add_argument("--chunk-runs", type=int, help="runs per chunk (default: automatic)")
    ap.add_argument("--out", required=True, help="output directory (rerun to resume)")
    ap.add_argument("--no-report", action="store_true", help="skip report.html")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--kill-once", nargs=2, metavar=("MARKER", "CHUNK"),
                    help=argparse.SUPPRESS)  # fault injection for the engines' tests
    a = ap.parse_args(argv)
    if a.workers is not None and a.workers < 1:
        ap.error(f"--workers must be >= 1, got {a.workers}")
    if a.chunk_runs is not None and a.chunk_runs < 1:
        ap.error(f"--chunk-runs must be >= 1, got {a.chunk_runs}")
    if a.address and a.engine == "local":
        ap.error("--address needs --engine dask or ray")
    try:
        spec = load_spec(a.spec)
    except SpecError as e:
        print(f"campaign: {e}", file=sys.stderr)
        return 2
    kill = (a.kill_once[0], int(a.kill_once[1])) if a.kill_once else None
    try:
        res = run_campaign(spec, a.out, engine=a.engine, workers=a.workers, address=a.address,
                           chunk_runs=a.chunk_runs, progress=Bar(not a.quiet),
                           report=not a.no_report, kill_once=kill)
    except SpecError as e:
        print(f"campaign: {e}", file=sys.stderr)
        return 2
    except EngineError as e:
        print(f"campaign: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # the output directory cannot be made or written
        print(f"campaign: cannot write {a.out}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\ncampaign: interrupted; finished chunks are kept, rerun to resume",
              file=sys.stderr)
        return 130
    rate = res.extra.get("vehicle_control_steps_per_s")
    print(f"campaign: {res.chunks} chunks ({res.skipped} resumed, {res.retried} retried) in "
          f"{res.wall_s:.1f} s on {res.engine} x{res.workers} (kernel {res.kernel}"
          + (f", {rate / 1e6:.2f} M vehicle-control-steps/s" if rate else "") + ")")
    print(f"campaign: {res.results}")
    print(f"campaign: {res.summary}")
    if res.report:
        print(f"campaign: {res.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
