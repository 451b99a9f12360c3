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

``--replay TLOG`` measures the follower alone, without a flight: the CPU time per simulated
second of reading ``TLOG`` in the pieces a live follower gets (``--piece-s`` of simulated time
each) into the telemetry model with the console's step lines, through the follower's path
(``RecordSplitter.feed_model``: ``follower`` with the page's model, ``console`` with the
console's own) and through the reference (every record split out and fed), alternated
``--rounds`` times; all must give the same step lines (the first two the same samples).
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
from typing import Any

import psutil

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "tools" / "sitl_launch.py"
sys.path.insert(0, str(ROOT))

from tools.bench_demo import Listener  # noqa: E402
from tools.procs import free_udp_port  # noqa: E402


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


class CpuSampler(threading.Thread):
    """CPU seconds (user + system) of the launcher itself (its threads: the view's server and
    the console progress; the analysis after the flight), of its children (the flight
    controller and the simulator) and of the browser's process tree, sampled every 0.1 s
    (the last sample of each process counts: CPU times only grow). With a ``listener``: also
    the CPU of the steady flight, between the samples at which the listener's first and its
    latest ATTITUDE_QUATERNION had come, with the simulated time between them
    (:meth:`steady`)."""

    def __init__(self, launcher_pid: int, listener: Listener | None = None) -> None:
        super().__init__(daemon=True)
        self.launcher_pid = launcher_pid
        self.listener = listener
        self.browser_pid: int | None = None
        self.cpu: dict[str, dict[int, float]] = {"launcher": {}, "pair": {}, "browser": {}}
        self._start: tuple[float, dict[str, float]] | None = None  # (sim s, CPU s per part)
        self._end: tuple[float, dict[str, float]] | None = None
        self.running = True

    @staticmethod
    def _cpu(p: psutil.Process) -> float:
        t = p.cpu_times()
        return float(t.user + t.system)

    def _sample(self) -> None:
        try:
            launcher = psutil.Process(self.launcher_pid)
            self.cpu["launcher"][launcher.pid] = self._cpu(launcher)
            for c in launcher.children(recursive=True):
                self.cpu["pair"][c.pid] = self._cpu(c)
        except psutil.Error:
            pass
        if self.browser_pid is not None:
            try:
                b = psutil.Process(self.browser_pid)
                for c in [b, *b.children(recursive=True)]:
                    self.cpu["browser"][c.pid] = self._cpu(c)
            except psutil.Error:
                pass

    def run(self) -> None:
        while self.running:
            self._sample()
            last = self.listener.last if self.listener is not None else None
            if last is not None:
                snap = (last[1], {k: sum(v.values()) for k, v in self.cpu.items()})
                if self._start is None:
                    self._start = snap
                elif self._end is None or last[1] > self._end[0]:
                    self._end = snap
            time.sleep(0.1)

    def steady(self) -> dict[str, float]:
        """CPU s per simulated s of each part during the steady flight (empty if too short)."""
        if self._start is None or self._end is None or self._end[0] - self._start[0] < 1.0:
            return {}
        ds = self._end[0] - self._start[0]
        return {k: (self._end[1][k] - self._start[1][k]) / ds for k in self.cpu}

    def totals(self) -> dict[str, float]:
        self.running = False
        self.join(2.0)
        return {k: sum(v.values()) for k, v in self.cpu.items()}


def run_once(
    mode: str, logs: Path, scenario: Path | None, chromium: str | None
) -> tuple[float, float, dict[str, float]]:
    """One flight; returns the launcher's wall time, s, the steady lockstep speed (simulated
    s per wall s, from outside) and the CPU s per simulated s of the launcher (the view's
    server and the console progress live in it), of the flight controller and simulator, and
    of the browser (see :class:`CpuSampler`)."""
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
    sampler = CpuSampler(proc.pid, listener)
    sampler.start()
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
                sampler.browser_pid = browser.pid

    t = threading.Thread(target=watch_stderr, daemon=True)
    t.start()
    assert proc.stdout is not None
    out = proc.stdout.read()
    proc.wait(timeout=600)
    cpu = sampler.totals()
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
    sim_s = max(s1, 1e-3)  # the flight's simulated time (its last ATTITUDE_QUATERNION)
    steady = {f"steady {k}": v for k, v in sampler.steady().items()}
    return (float(json.loads(out)["wall_time_s"]), (s1 - s0) / (w1 - w0),
            {**{k: v / sim_s for k, v in cpu.items()}, **steady})


def _follow_tlog(data: bytes, piece: int, fast: bool, console: bool = False
                 ) -> tuple[Any, list[str]]:
    """The console follower on ``data`` read ``piece`` bytes at a time (see the module doc);
    ``console``: the console's own model (the launcher's without a page)."""
    from view.console import StepAnnouncer
    from view.telemetry import RecordSplitter, TelemetryModel

    model = TelemetryModel(console=console)
    steps = StepAnnouncer(model)
    sp = RecordSplitter()
    lines: list[str] = []
    for a in range(0, len(data), piece):
        if fast:
            sp.feed_model(data[a : a + piece], model, 0.0)
        else:
            for stamp, pkt in sp.feed(data[a : a + piece], model.wanted):
                model.feed(stamp, pkt, 0.0)
        lines += steps.poll()
    lines += steps.finish()
    return model, lines


def replay_bench(tlog: Path, rounds: int, piece_s: float) -> int:
    """``--replay``: the follower's CPU per simulated second, fast path against reference."""
    try:
        data = tlog.read_bytes()
    except OSError as exc:
        raise SystemExit(f"bench_view: cannot read {tlog}: {exc.strerror or exc}") from None
    model, ref_lines = _follow_tlog(data, len(data) or 1, fast=False)
    sim_s = model.frame.t
    if not model.samples or sim_s <= 0:
        raise SystemExit(f"bench_view: {tlog} holds no attitude samples (is it our tlog?)")
    piece = max(1, int(len(data) / sim_s * piece_s))
    cpu: dict[str, list[float]] = {"reference": [], "follower": [], "console": []}
    out: dict[str, tuple[Any, list[str]]] = {}
    for _ in range(max(1, rounds)):
        for name in cpu:
            t0 = time.process_time()
            out[name] = _follow_tlog(data, piece, fast=name != "reference",
                                     console=name == "console")
            cpu[name].append((time.process_time() - t0) / sim_s)
    same = (list(out["reference"][0].samples) == list(out["follower"][0].samples)
            and out["reference"][1] == out["follower"][1] == out["console"][1])
    print(f"{tlog}: {sim_s:.1f} s simulated, {len(data) / 1e6:.2f} MB, pieces of {piece} bytes "
          f"({piece_s:g} s simulated); samples and step lines identical: {same}")
    for name, v in cpu.items():
        print(f"{name:<9} CPU per simulated s: median {statistics.median(v) * 1e3:.2f} ms, "
              f"min {min(v) * 1e3:.2f} ms ({len(v)} rounds)")
    for name in ("follower", "console"):
        ratio = statistics.median(
            f / r for f, r in zip(cpu[name], cpu["reference"], strict=True))
        print(f"{name} / reference, median of paired ratios: {ratio:.3f}")
    print("load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    return 0 if same else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    p.add_argument("--scenario", type=Path, default=None, help="scenario (default: the demo)")
    p.add_argument("--modes", default="base,progress,view",
                   help="comma-separated, base first (default %(default)s)")
    p.add_argument("--replay", type=Path, default=None, metavar="TLOG",
                   help="measure the follower alone on this tlog (no flight)")
    p.add_argument("--piece-s", type=float, default=2.25,
                   help="--replay: simulated seconds per read (default 2.25: a 0.25 s "
                        "console period at 9x real time)")
    args = p.parse_args(argv)
    if args.replay is not None:
        return replay_bench(args.replay, args.rounds, args.piece_s)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not modes or modes[0] != "base" or not set(modes) <= {"base", "progress", "view"}:
        p.error("--modes: base first, then any of progress, view")
    chromium = _chromium()
    if chromium is None:
        print("bench_view: no chromium (bash scripts/browser.sh): the view runs without a "
              "browser", file=sys.stderr)
    times: dict[str, list[float]] = {m: [] for m in modes}
    speeds: dict[str, list[float]] = {m: [] for m in modes}
    cpus: dict[str, list[dict[str, float]]] = {m: [] for m in modes}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for mode in times:
                wall, steady, cpu = run_once(mode, Path(tmp), args.scenario, chromium)
                times[mode].append(wall)
                speeds[mode].append(steady)
                cpus[mode].append(cpu)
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
    for m, v in cpus.items():
        # CPU s per simulated s: the load least disturbs it (each part's median over the rounds)
        parts = {k: statistics.median(c[k] for c in v) for k in ("launcher", "pair", "browser")}
        extra = statistics.median(
            c["launcher"] - b["launcher"] for c, b in zip(v, cpus["base"], strict=True))
        print(f"{m:<9} CPU s per sim s, whole run: launcher (view server, progress, analysis) "
              f"{parts['launcher']:.4f} (paired minus base {extra:+.4f}), flight controller + "
              f"simulator {parts['pair']:.4f}, browser {parts['browser']:.4f}")
        keys = ("steady launcher", "steady pair", "steady browser")
        if all(k in c for c in v for k in keys):
            st = {k: statistics.median(c[k] for c in v) for k in keys}
            print(f"{m:<9} CPU s per sim s, steady flight: launcher {st[keys[0]]:.4f}, flight "
                  f"controller + simulator {st[keys[1]]:.4f}, browser {st[keys[2]]:.4f} "
                  f"(view cost: {(st[keys[0]] + st[keys[2]]) / st[keys[1]]:.1%} of the pair's)")
    print("load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
