#!/usr/bin/env python3
"""The speed of what the user runs (`bash scripts/fly.sh`), measured from outside, against a bare
pymavlink lockstep skeleton measured in the same run.

    .venv/bin/python tools/bench_demo.py                    # 5 alternating rounds, a table
    .venv/bin/python tools/bench_demo.py --rounds 9 --before /tmp/main   # + another checkout
    .venv/bin/python tools/bench_demo.py --json             # the same as JSON on stdout

Every round runs, one after the other (so a change in machine load hits all of them alike):

- ``skeleton``: two processes exchanging HIL_ACTUATOR_CONTROLS and ATTITUDE_QUATERNION in
  lockstep over UDP on 127.0.0.1 with pymavlink's codec (``MAVLink.parse_buffer``,
  ``msg.pack``), blocking sockets, no physics, no law, no log: the floor of a two-process
  Python MAVLink lockstep on this machine. Its factor is simulated time (2 ms per exchange, as
  the demo's 500 Hz loop) over the wall time of the exchanges after a warm-up.
- ``demo``: ``tools/sitl_launch.py`` exactly as ``bash scripts/fly.sh`` runs it (the default
  scenario, lockstep, the test stand, ``--can auto``), except that the flight controller's
  ground-station endpoints are two free ports instead of 14550 and 14540 (so another run on
  the machine cannot reach our listener); a ground station listens on the first. Two figures:
  *steady*: simulated time of the first and last ATTITUDE_QUATERNION it receives over the wall
  time between them; *whole command*: the simulated time the launcher reports over the wall time
  of the launcher process (start-up, link, flight, analysis and exit).
- ``can none``: the same with ``--can none``.
- with ``--before DIR``: the demo and ``--can none`` of the checkout ``DIR`` too (for example
  ``git archive`` of main), run with this interpreter.

Then the law step (``tools/bench_law.py --quick``, law update + mixer mix) of each checkout.

Each figure is the median over the rounds, and its ratio to the skeleton's median factor (for
the law step: its share of one skeleton exchange). The load average is recorded before and after
every run. No assertion on speed: targets are reported as met or not. Exit 0 when every run
completed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from protocol.mavlink import split_v2_packets  # noqa: E402
from tools.procs import free_udp_port  # noqa: E402

PERIOD_S = 0.002  # the demo's control period (500 Hz): one exchange = 2 ms of simulated time
ATTITUDE_QUATERNION_ID = 31
TARGETS = {"steady": 20.0, "whole": 12.0, "can_none": 30.0, "law_us": 10.0}


# ---------------------------------------------------------------------------------------------
# The skeleton: a bare pymavlink lockstep pair


def skeleton_sim(port: int) -> int:
    """The skeleton's simulator: answer every HIL_ACTUATOR_CONTROLS with ATTITUDE_QUATERNION."""
    from pymavlink.dialects.v20 import common as mavlink

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=51)
    t_ms = 0
    while True:
        data, addr = sock.recvfrom(65535)
        msgs = mav.parse_buffer(data) or []
        for m in msgs:
            if m.get_msgId() != mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
                continue
            if m.mode == 255:  # the end
                return 0
            t_ms += 2
            out = mavlink.MAVLink_attitude_quaternion_message(
                t_ms, 1.0, 0.0, 0.0, 0.0, 0.01, 0.02, 0.03, [0.0, 0.0, 0.0, 0.0])
            sock.sendto(out.pack(mav), addr)


def skeleton_fc(port: int, exchanges: int, warmup: int) -> int:
    """The skeleton's flight controller: ``warmup + exchanges`` lockstep exchanges, then prints
    ``exchanges wall_s`` (the wall time of the exchanges after the warm-up)."""
    from pymavlink.dialects.v20 import common as mavlink

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    sim = ("127.0.0.1", port)
    controls = [0.5, 0.5, 0.5, 0.5] + [0.0] * 12

    def send(t_us: int, mode: int) -> None:
        msg = mavlink.MAVLink_hil_actuator_controls_message(t_us, controls, mode, 1)
        sock.sendto(msg.pack(mav), sim)

    for _ in range(200):  # the simulator may not be bound yet
        send(0, 128)
        try:
            data = sock.recv(65535)
            break
        except TimeoutError:
            continue
    else:
        return 1
    t0 = 0.0
    done = 0
    while done < warmup + exchanges:
        if done == warmup:
            t0 = time.perf_counter()
        for m in mav.parse_buffer(data) or []:
            if m.get_msgId() == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
                send(m.time_boot_ms * 1000, 128)
        done += 1
        data = sock.recv(65535)
    wall = time.perf_counter() - t0
    send(0, 255)
    print(f"{exchanges} {wall:.6f}")
    return 0


@dataclass
class SkeletonRun:
    exchanges: int
    wall_s: float
    factor: float  # simulated s per wall s
    us_per_exchange: float
    load: tuple[float, float]
    cpu_s: float = float("nan")  # user + system CPU of both processes, whole run


def run_skeleton(exchanges: int, warmup: int = 500) -> SkeletonRun:
    """One skeleton pair (two processes of this interpreter)."""
    port = free_udp_port()
    me = str(Path(__file__).resolve())
    load0 = os.getloadavg()[0]
    ru0 = os.times()
    sim = subprocess.Popen([sys.executable, me, "--skeleton-sim", str(port)],
                           stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    try:
        out = subprocess.run(
            [sys.executable, me, "--skeleton-fc", str(port), str(exchanges), str(warmup)],
            capture_output=True, text=True, timeout=300, check=False)
        if out.returncode != 0:
            raise RuntimeError(f"skeleton fc exited {out.returncode}: {out.stderr[-400:]}")
        n_text, wall_text = out.stdout.split()
        sim.wait(5.0)
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait()
    ru1 = os.times()
    cpu = (ru1.children_user - ru0.children_user) + (ru1.children_system - ru0.children_system)
    n, wall = int(n_text), float(wall_text)
    return SkeletonRun(n, wall, n * PERIOD_S / wall, 1e6 * wall / n, (load0, os.getloadavg()[0]),
                       cpu)


# ---------------------------------------------------------------------------------------------
# The demo, from outside


class Listener(threading.Thread):
    """A passive ground station on 127.0.0.1:``port``: stamps every ATTITUDE_QUATERNION (its
    ``time_boot_ms``) with the wall clock at reception. Sends nothing."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.settimeout(0.05)
        self.first: tuple[float, float] | None = None  # (wall s, sim s)
        self.last: tuple[float, float] | None = None
        self.count = 0
        self.running = True

    def run(self) -> None:
        while self.running:
            try:
                data = self.sock.recv(65535)
            except (TimeoutError, OSError):
                continue
            now = time.perf_counter()
            # the FC sends a control period's packets in one datagram: look at each
            for msg_id, i in split_v2_packets(data):
                if msg_id == ATTITUDE_QUATERNION_ID:
                    payload = data[i + 10:i + 10 + data[i + 1]] + bytes(4)
                    t_sim = struct.unpack_from("<I", payload)[0] / 1000.0
                    self.count += 1
                    if self.first is None:
                        self.first = (now, t_sim)
                    self.last = (now, t_sim)

    def close(self) -> None:
        self.running = False
        self.join(2.0)
        self.sock.close()


@dataclass
class DemoRun:
    label: str
    checkout: str
    can: str
    steady: float  # simulated s / wall s between the first and last ATTITUDE_QUATERNION
    whole: float  # simulated s (launcher) / wall s of the launcher process
    sim_s: float
    wall_s: float
    steady_sim_s: float
    steady_wall_s: float
    cpu_s: float  # user + system CPU of the launcher and its children
    exit_code: int
    load: tuple[float, float]
    extra_args: list[str] = field(default_factory=list)


def run_demo(checkout: Path, can: str, workdir: Path, label: str,
             extra: list[str] | None = None, timeout_s: float = 300.0) -> DemoRun:
    """``tools/sitl_launch.py`` of ``checkout`` once (its default scenario unless ``extra`` says
    otherwise), measured from outside."""
    gcs, spare = free_udp_port(), free_udp_port()
    listener = Listener(gcs)
    listener.start()
    argv = [sys.executable, str(checkout / "tools" / "sitl_launch.py"),
            "--gcs-port", f"{gcs}:0", "--gcs-port", f"{spare}:0",
            "--log-dir", str(workdir), "--can", can, *(extra or [])]
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)  # the launcher puts its own checkout first
    load0 = os.getloadavg()[0]
    ru0 = os.times()
    t0 = time.perf_counter()
    try:
        out = subprocess.run(argv, cwd=str(checkout), env=env, capture_output=True, text=True,
                             timeout=timeout_s, check=False)
        wall = time.perf_counter() - t0
    finally:
        listener.close()
    ru1 = os.times()
    cpu = (ru1.children_user - ru0.children_user) + (ru1.children_system - ru0.children_system)
    m = re.search(r"([\d.]+) s simulated in", out.stdout)
    if out.returncode != 0 or m is None or listener.first is None or listener.last is None:
        raise RuntimeError(f"{label}: launcher exited {out.returncode}: "
                           f"{(out.stdout + out.stderr)[-600:]}")
    sim_s = float(m.group(1))
    (w0, s0), (w1, s1) = listener.first, listener.last
    return DemoRun(label, str(checkout), can, (s1 - s0) / (w1 - w0), sim_s / wall, sim_s, wall,
                   s1 - s0, w1 - w0, cpu, out.returncode, (load0, os.getloadavg()[0]),
                   list(extra or []))


def law_step_us(checkout: Path) -> float:
    """``tools/bench_law.py --quick`` of ``checkout``: law update + mixer mix, us per step."""
    out = subprocess.run([sys.executable, str(checkout / "tools" / "bench_law.py"), "--quick"],
                         cwd=str(checkout), capture_output=True, text=True, timeout=300,
                         check=False)
    m = re.search(r"step = ([\d.]+) us median", out.stdout)
    if out.returncode != 0 or m is None:
        raise RuntimeError(f"bench_law of {checkout} exited {out.returncode}: "
                           f"{out.stderr[-400:]}")
    return float(m.group(1))


# ---------------------------------------------------------------------------------------------
# The report


def _median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


def summarize(skeletons: list[SkeletonRun], demos: list[DemoRun],
              laws: dict[str, list[float]]) -> dict[str, Any]:
    """Medians per (checkout label, figure) and their ratio to the skeleton's median."""
    skel = _median([s.factor for s in skeletons])
    skel_us = _median([s.us_per_exchange for s in skeletons])
    rows: list[dict[str, Any]] = [{
        "figure": "skeleton: bare pymavlink lockstep", "checkout": "-", "value": skel,
        "unit": "x real time", "vs_skeleton": 1.0, "target": None, "n": len(skeletons),
        "cpu_s_per_sim_s": _median([s.cpu_s / ((s.exchanges + 500) * PERIOD_S)
                                    for s in skeletons])}]
    groups: dict[tuple[str, str], list[DemoRun]] = {}
    for d in demos:
        groups.setdefault((d.label, d.can), []).append(d)
    for (label, can), runs in groups.items():
        name = "default demo (--can auto)" if can == "auto" else f"--can {can}"
        steady = _median([r.steady for r in runs])
        whole = _median([r.whole for r in runs])
        cpu = _median([r.cpu_s / r.sim_s for r in runs])
        t_steady = TARGETS["steady"] if can == "auto" else TARGETS["can_none"]
        rows.append({"figure": f"{name}: steady lockstep", "checkout": label, "value": steady,
                     "unit": "x real time", "vs_skeleton": steady / skel, "target": t_steady,
                     "n": len(runs), "cpu_s_per_sim_s": cpu})
        rows.append({"figure": f"{name}: whole command", "checkout": label, "value": whole,
                     "unit": "x real time", "vs_skeleton": whole / skel,
                     "target": TARGETS["whole"] if can == "auto" else None, "n": len(runs)})
    for label, xs in laws.items():
        us = _median(xs)
        rows.append({"figure": "law step (law + mixer)", "checkout": label, "value": us,
                     "unit": "us", "vs_skeleton": us / skel_us, "target": TARGETS["law_us"],
                     "n": len(xs)})
    return {"skeleton_factor": skel, "skeleton_us_per_exchange": skel_us, "rows": rows}


def _met(row: dict[str, Any]) -> str:
    t = row["target"]
    if t is None:
        return ""
    ok = row["value"] <= t if row["unit"] == "us" else row["value"] >= t
    return f"{'met' if ok else 'NOT met'} (target {'<=' if row['unit'] == 'us' else '>='} {t:g})"


def table(summary: dict[str, Any], command: str, loads: list[float]) -> str:
    lines = [f"command: `{command}`",
             f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
             f"Python {platform.python_version()}; 1-min load average during the runs: "
             f"median {_median(loads):.2f}, min {min(loads):.2f}, max {max(loads):.2f}",
             "",
             "| figure | checkout | median | vs skeleton | runs | CPU s per sim s | target |",
             "| --- | --- | ---: | ---: | ---: | ---: | --- |"]
    for r in summary["rows"]:
        val = f"{r['value']:.2f} us" if r["unit"] == "us" else f"{r['value']:.1f}x"
        ratio = (f"{r['vs_skeleton']:.2f} of an exchange" if r["unit"] == "us"
                 else f"{r['vs_skeleton']:.2f}")
        cpu = r.get("cpu_s_per_sim_s")
        cpu_text = "" if cpu is None else f"{cpu:.3f}"
        lines.append(f"| {r['figure']} | {r['checkout']} | {val} | {ratio} | {r['n']} | "
                     f"{cpu_text} | {_met(r)} |")
    lines.append("")
    lines.append("CPU s per sim s: user + system CPU of all processes of a run (start-up and "
                 "analysis included) over its simulated time.")
    lines.append("")
    lines.append(f"skeleton: {summary['skeleton_us_per_exchange']:.0f} us per exchange")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--skeleton-sim"]:
        return skeleton_sim(int(argv[1]))
    if argv[:1] == ["--skeleton-fc"]:
        return skeleton_fc(int(argv[1]), int(argv[2]), int(argv[3]))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds (default 5)")
    ap.add_argument("--before", type=Path, action="append", default=[], metavar="DIR",
                    help="also run this checkout's launcher and bench_law (repeatable)")
    ap.add_argument("--no-can-none", action="store_true", help="skip the --can none runs")
    ap.add_argument("--no-law", action="store_true", help="skip the law step")
    ap.add_argument("--exchanges", type=int, default=11_500,
                    help="skeleton exchanges per run (default 11500 = the demo's 23 s)")
    ap.add_argument("--launcher-arg", action="append", default=[], metavar="ARG",
                    help="one more argument for every launcher run (e.g. --launcher-arg=--fast;"
                    " a --scenario for a short smoke run)")
    ap.add_argument("--variant", action="append", default=[], metavar="ARGS",
                    help="also run this checkout's demo with these launcher arguments, e.g. "
                    "--variant=--fast or '--variant=--fast --no-pin' (repeatable)")
    ap.add_argument("--json", action="store_true", help="print JSON on stdout (table on stderr)")
    args = ap.parse_args(argv)
    if args.rounds < 1 or args.exchanges < 100:
        ap.error("--rounds must be >= 1 and --exchanges >= 100")
    checkouts = [("this", ROOT)] + [(f"before{i or ''}:{d}", d.resolve())
                                    for i, d in enumerate(args.before)]
    variants = [(f"this {v}", v.split()) for v in args.variant]
    for _label, d in checkouts:
        if not (d / "tools" / "sitl_launch.py").exists():
            ap.error(f"{d} has no tools/sitl_launch.py")
    cans = ["auto"] + ([] if args.no_can_none else ["none"])
    command = "python tools/bench_demo.py " + " ".join(argv)
    skeletons: list[SkeletonRun] = []
    demos: list[DemoRun] = []
    laws: dict[str, list[float]] = {label: [] for label, _ in checkouts}
    loads: list[float] = []
    errors: list[str] = []

    def progress(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.rounds):
            try:
                s = run_skeleton(args.exchanges)
                skeletons.append(s)
                loads += list(s.load)
                progress(f"round {k + 1}: skeleton {s.factor:.1f}x ({s.us_per_exchange:.0f} us)")
            except Exception as exc:  # report and go on: the other figures still count
                errors.append(f"skeleton: {exc}")
            for label, d in checkouts:
                for can in cans:
                    try:
                        r = run_demo(d, can, Path(tmp), label, args.launcher_arg)
                        demos.append(r)
                        loads += list(r.load)
                        progress(f"round {k + 1}: {label} --can {can}: steady {r.steady:.1f}x, "
                                 f"whole {r.whole:.1f}x, CPU {r.cpu_s:.1f} s, load "
                                 f"{r.load[0]:.1f}")
                    except Exception as exc:
                        errors.append(f"{label} --can {can}: {exc}")
                if label == "this":
                    for vlabel, vargs in variants:
                        try:
                            r = run_demo(d, "auto", Path(tmp), vlabel,
                                         [*args.launcher_arg, *vargs])
                            demos.append(r)
                            loads += list(r.load)
                            progress(f"round {k + 1}: {vlabel}: steady {r.steady:.1f}x, whole "
                                     f"{r.whole:.1f}x, CPU {r.cpu_s:.1f} s")
                        except Exception as exc:
                            errors.append(f"{vlabel}: {exc}")
                if not args.no_law and k < 3:
                    try:
                        laws[label].append(law_step_us(d))
                    except Exception as exc:
                        errors.append(f"law {label}: {exc}")
    laws = {k: v for k, v in laws.items() if v}
    summary = summarize(skeletons, demos, laws)
    text = table(summary, command, loads or [float("nan")])
    if args.json:
        print(text, file=sys.stderr)
        print(json.dumps({"command": command, "summary": summary, "errors": errors,
                          "loads": loads, "skeletons": [asdict(s) for s in skeletons],
                          "demos": [asdict(d) for d in demos], "laws": laws}, indent=1))
    else:
        print(text)
    for e in errors:
        print(f"error: {e}", file=sys.stderr)
    return 1 if errors or not skeletons else 0


if __name__ == "__main__":
    raise SystemExit(main())
