#!/usr/bin/env python3
"""What the live view costs the flight: the default demo in lockstep, three ways, interleaved.

- ``base``: ``sitl_launch.py --no-progress`` (no console progress, no view);
- ``progress``: the default (one line per step on the console, from the tlog);
- ``view``: ``--view`` with headless Chromium showing the page for the whole flight (it polls
  ten times a second, as a person's browser does).

Reports, for each, the median wall time (the launcher's own ``wall_time_s``, start-up and the
view's wait for the browser included) and the steady lockstep speed measured from outside (a
passive ground station: simulated time of the first and last ATTITUDE_QUATERNION it receives
over the wall time between them, as tools/bench_demo.py measures it), with the ratios to
``base`` measured in the same run. The issue's budget: the view may slow the flight by at most
10 %.

    python tools/bench_view.py [--rounds 3] [--modes base,progress,view] [--scenario FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "tools" / "sitl_launch.py"
sys.path.insert(0, str(ROOT))

from tools.bench_demo import Listener  # noqa: E402
from tools.procs import free_udp_port  # noqa: E402


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def run_once(
    mode: str, logs: Path, scenario: Path | None, chromium: str | None
) -> tuple[float, float]:
    """One flight; returns the launcher's wall time, s, and the steady lockstep speed (simulated
    s per wall s, from outside)."""
    gcs, spare = free_udp_port(), free_udp_port()
    listener = Listener(gcs)
    listener.start()
    argv = [sys.executable, str(LAUNCH), "--json", "--log-dir", str(logs),
            "--gcs-port", f"{gcs}:0", "--gcs-port", f"{spare}:0"]
    if scenario is not None:
        argv += ["--scenario", str(scenario)]
    if mode == "base":
        argv.append("--no-progress")
    if mode == "view":
        argv += ["--view", "0"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=str(ROOT))
    browser: subprocess.Popen[bytes] | None = None
    profile = tempfile.mkdtemp(prefix="bench_view_")

    err: list[str] = []

    def watch_stderr() -> None:
        nonlocal browser
        assert proc.stderr is not None
        for line in proc.stderr:
            err.append(line)
            if "live view on " in line and chromium is not None and browser is None:
                url = line.split("live view on ")[1].split()[0]
                browser = subprocess.Popen(
                    [chromium, "--headless", "--no-sandbox", "--disable-gpu",
                     "--disable-background-networking", "--disable-component-update",
                     "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
                     "--remote-debugging-port=0", "--window-size=1260,720", url],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                    start_new_session=True,
                )

    t = threading.Thread(target=watch_stderr, daemon=True)
    t.start()
    assert proc.stdout is not None
    out = proc.stdout.read()
    proc.wait(timeout=600)
    listener.close()
    t.join(timeout=5)
    if browser is not None:
        os.killpg(browser.pid, signal.SIGTERM)
        browser.wait(timeout=10)
    shutil.rmtree(profile, ignore_errors=True)
    if proc.returncode != 0:
        tail = "".join(err[-20:]) + out[-3000:]
        raise SystemExit(f"bench_view: the {mode} run failed with {proc.returncode}:\n{tail}")
    if listener.first is None or listener.last is None:
        raise SystemExit(f"bench_view: the {mode} run sent no ATTITUDE_QUATERNION to the listener")
    (w0, s0), (w1, s1) = listener.first, listener.last
    return float(json.loads(out)["wall_time_s"]), (s1 - s0) / (w1 - w0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    p.add_argument("--scenario", type=Path, default=None, help="scenario (default: the demo)")
    p.add_argument("--modes", default="base,progress,view",
                   help="comma-separated, base first (default %(default)s)")
    args = p.parse_args(argv)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not modes or modes[0] != "base" or not set(modes) <= {"base", "progress", "view"}:
        p.error("--modes: base first, then any of progress, view")
    chromium = _chromium()
    if chromium is None:
        print("bench_view: no chromium (bash scripts/browser.sh): the view runs without a "
              "browser", file=sys.stderr)
    times: dict[str, list[float]] = {m: [] for m in modes}
    speeds: dict[str, list[float]] = {m: [] for m in modes}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for mode in times:
                wall, steady = run_once(mode, Path(tmp), args.scenario, chromium)
                times[mode].append(wall)
                speeds[mode].append(steady)
                time.sleep(0.5)
            print(f"round {r + 1}: " + ", ".join(
                f"{m} {times[m][-1]:.2f} s (steady {speeds[m][-1]:.1f}x)" for m in times),
                file=sys.stderr)
    med = {m: statistics.median(v) for m, v in times.items()}
    base = med["base"]
    for m, v in med.items():
        # each round's ratio to the base run next to it: the machine's load drifts slowly
        paired = statistics.median(x / b for x, b in zip(times[m], times["base"], strict=True))
        print(f"{m:<9} median {v:6.2f} s  ratio of medians {v / base:5.3f}  median of paired "
              f"ratios {paired:5.3f}  (runs: {', '.join(f'{x:.2f}' for x in times[m])})")
    sbase = statistics.median(speeds["base"])
    for m, v in speeds.items():
        # slowdown of the steady lockstep: base speed over this mode's, paired per round
        paired = statistics.median(b / x for x, b in zip(v, speeds["base"], strict=True))
        print(f"{m:<9} steady {statistics.median(v):5.1f}x real time  slowdown (base / this) "
              f"{sbase / statistics.median(v):5.3f}, paired {paired:5.3f}  "
              f"(runs: {', '.join(f'{x:.1f}' for x in v)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
