#!/usr/bin/env python3
"""Is the flight the same after a speed change? Fly the default demo with the same seed from
this checkout and from another one (e.g. ``git archive`` of main), then compare.

    .venv/bin/python tools/flight_ab.py --before /tmp/main            # CAN on, as fly.sh
    .venv/bin/python tools/flight_ab.py --before /tmp/main --can none --seed 3

Each checkout's ``tools/sitl_launch.py`` runs from its own folder with this interpreter
(lockstep, the default scenario, ``--seed``). Compared:

- the control traffic in the flight controller's tlog, packet by packet, as two sequences:
  the lockstep pair (the simulator's ATTITUDE_QUATERNION and HIL_STATE_QUATERNION, the
  HIL_ACTUATOR_CONTROLS) from the simulator's first packet on (before it the flight controller
  says hello on the wall clock), and the ground-station streams on simulation time (ATTITUDE,
  ATTITUDE_QUATERNION, ATTITUDE_TARGET, ACTUATOR_CONTROL_TARGET, SERVO_OUTPUT_RAW) after t = 0
  (the t = 0 tick races the simulator's first answer): type, source and payload bytes (not
  the sequence numbers, which the wall-clock HEARTBEAT/SYS_STATUS interleave; in the pair, a
  packet equal to the previous one of its type and source is a lockstep resend, a copy, and is
  skipped: a loaded machine makes them);
- the launcher's step table (every line of its report but the wall time and the log paths).

Prints what differs; exit 0 when both are identical, 1 when not, 2 when a run failed.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SIM_COMPONENT = 51  # the simulator's MAVLink component ID (MAV_COMP_ID_... of sitl/process.py)
KEEP = ("ATTITUDE_QUATERNION", "HIL_STATE_QUATERNION", "HIL_ACTUATOR_CONTROLS", "ATTITUDE",
        "ATTITUDE_TARGET", "ACTUATOR_CONTROL_TARGET", "SERVO_OUTPUT_RAW")


def _fly(checkout: Path, log_dir: Path, seed: int, can: str) -> tuple[str, Path]:
    argv = [sys.executable, "tools/sitl_launch.py", "--seed", str(seed), "--can", can,
            "--log-dir", str(log_dir), "--no-progress"]
    out = subprocess.run(argv, cwd=str(checkout), capture_output=True, text=True, timeout=600)
    if out.returncode != 0:
        raise RuntimeError(f"{checkout}: launcher exit {out.returncode}:\n{out.stderr[-2000:]}")
    logs = sorted(log_dir.glob("**/*fc.tlog"))
    if not logs:
        raise RuntimeError(f"{checkout}: no tlog under {log_dir}")
    return out.stdout, logs[-1]


def _traffic(tlog: Path) -> list[tuple[str, int, int, bytes]]:
    """The kept packets from the simulator's first packet on (before it, the flight controller
    says hello on the wall clock, 10 Hz, as many times as the start-up takes: not the flight)."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(tlog))
    out = []
    started = False
    last: dict[tuple[str, int, int], bytes] = {}
    while (msg := conn.recv_match(blocking=False)) is not None:
        kind = msg.get_type()
        started = started or msg.get_srcComponent() == SIM_COMPONENT
        if kind not in KEEP:
            continue
        if kind not in PAIR or msg.get_srcComponent() != SIM_COMPONENT and kind != PAIR[2]:
            # a stream: its t = 0 tick races the simulator's first answer (ATTITUDE needs one)
            if getattr(msg, "time_boot_ms", None) or getattr(msg, "time_usec", 0):
                out.append((kind, msg.get_srcSystem(), msg.get_srcComponent(),
                            bytes(msg.get_payload())))
            continue
        if started:
            key = (kind, msg.get_srcSystem(), msg.get_srcComponent())
            payload = bytes(msg.get_payload())
            if last.get(key) == payload:
                continue  # a lockstep resend (50 ms of wall clock without an answer): a copy
            last[key] = payload
            out.append((*key, payload))
    conn.close()
    return out


PAIR = ("ATTITUDE_QUATERNION", "HIL_STATE_QUATERNION", "HIL_ACTUATOR_CONTROLS")


def _split(packets: list[tuple[str, int, int, bytes]]) -> list[tuple[str, int, int, bytes]]:
    """The lockstep pair's packets in order, then the ground-station streams' in order."""
    def in_pair(p: tuple[str, int, int, bytes]) -> bool:
        return p[0] in PAIR and (p[0] != "ATTITUDE_QUATERNION" or p[2] == SIM_COMPONENT)

    return [p for p in packets if in_pair(p)] + [p for p in packets if not in_pair(p)]


def _report(stdout: str) -> list[str]:
    # the wall time and the log paths differ run to run; everything else is the flight's
    return [line for line in stdout.splitlines()
            if "wall" not in line and not re.search(r"\.tlog|\.asc|log dir", line)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, required=True, metavar="DIR",
                    help="the other checkout (e.g. git archive of main)")
    ap.add_argument("--seed", type=int, default=7, help="seed of both flights (7)")
    ap.add_argument("--can", default="auto", help="--can of both flights (auto, as fly.sh)")
    args = ap.parse_args(argv)
    if not (args.before / "tools" / "sitl_launch.py").is_file():
        print(f"flight_ab: {args.before} has no tools/sitl_launch.py", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="flight_ab_") as tmp:
        try:
            out_a, log_a = _fly(args.before, Path(tmp) / "before", args.seed, args.can)
            out_b, log_b = _fly(ROOT, Path(tmp) / "after", args.seed, args.can)
        except (RuntimeError, subprocess.TimeoutExpired) as exc:
            print(f"flight_ab: {exc}", file=sys.stderr)
            return 2
        # two sequences each: the lockstep pair, and the flight controller's streams (at the
        # start, whether the first stream tick is logged before or after the simulator's first
        # packet is a race of the two processes; within each sequence the order is the flight's)
        ta, tb = _split(_traffic(log_a)), _split(_traffic(log_b))
    ra, rb = _report(out_a), _report(out_b)
    same_traffic, same_report = ta == tb, ra == rb
    print(f"seed {args.seed}, --can {args.can}: tlog control packets {len(ta)} before, "
          f"{len(tb)} after: {'identical' if same_traffic else 'DIFFERENT'}")
    if not same_traffic:
        first = next((i for i, (x, y) in enumerate(zip(ta, tb, strict=False)) if x != y),
                     min(len(ta), len(tb)))
        a = ta[first] if first < len(ta) else None
        b = tb[first] if first < len(tb) else None
        print(f"  first difference at packet {first}: {a} vs {b}")
    print(f"report and step table ({len(ra)} lines): {'identical' if same_report else 'DIFFERENT'}")
    if not same_report:
        for x, y in zip(ra, rb, strict=False):
            if x != y:
                print(f"  before: {x}\n  after:  {y}")
    return 0 if same_traffic and same_report else 1


if __name__ == "__main__":
    raise SystemExit(main())
