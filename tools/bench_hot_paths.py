#!/usr/bin/env python3
"""The per-period CAN paths and the start-up of this checkout against another one (e.g.
``git archive`` of main), alternating, in separate processes with this interpreter.

    .venv/bin/python tools/bench_hot_paths.py --before /tmp/main            # 5 rounds
    .venv/bin/python tools/bench_hot_paths.py --before /tmp/main --rounds 9 --periods 20000

Per round and checkout (each a fresh process, run from the checkout's folder):

- ``sim CAN rx``: the simulator's ESC nodes taking one RawCommand per period from a sender on
  the same ``udploop`` bus, us per period (median): ``poll`` (``CanEscs.poll``: the default
  demo, ``--actuators mavlink``) and ``lockstep wait`` (``CanEscs.wait_command``: ``--actuators
  can`` or ``auto`` in lockstep);
- ``fc CAN tx``: the flight controller's ``CanOutput.send_motors`` with its ``.asc`` log, us per
  period (median; the bus's receiver reads between periods, as the simulator does);
- ``start fc`` / ``start sitl`` / ``start launcher``: user + system CPU of ``python -m fc
  --help``, ``python -m sitl --help``, ``python tools/sitl_launch.py --help``, s (the imports
  of each start).

Then, in this process, the 50 Hz ground-station streams' encoding: pymavlink's ``pack``
against ``protocol/mavpack.py`` (this checkout only), us per packet.

Each CAN run also prints a hash of what came out (the decoded commands and counters; the
frames and the log without its times): both checkouts must print the same. Medians over the
rounds; the load average is printed before and after. No assertion on speed.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_RX = r'''
import hashlib, random, sys, time
sys.path.insert(0, ".")
from protocol import dronecan as dc
from protocol.canbus import free_udploop_base, open_bus
from sitl.can_escs import CanEscs
from sitl.vehicle import default_vehicle
n = int(sys.argv[1])
spec = f"udploop:127.0.0.1:{free_udploop_base()}"
tx = open_bus(spec)
escs = CanEscs(spec, default_vehicle()).open()
can_id = dc.make_can_id(16, dc.RawCommand.DATA_TYPE_ID, 10)
rng, h, times = random.Random(1), hashlib.sha256(), []
for k in range(n):
    payload = dc.RawCommand(tuple(rng.randrange(0, 8192) for _ in range(4))).encode()
    tx.send_extended([(can_id, payload + bytes((0xC0 | (k & 31),)))])
    t0 = time.perf_counter()
    got = escs.poll() if sys.argv[2] == "poll" else escs.wait_command(k)
    times.append(time.perf_counter() - t0)
    h.update(repr((got, escs.command, escs.last_tid)).encode())
h.update(repr((escs.stats.raw_commands, escs.ports[0].counters.rx)).encode())
print(sorted(times)[len(times) // 2] * 1e6, h.hexdigest()[:16])
escs.close(); tx.shutdown()
'''

_TX = r'''
import hashlib, random, sys, tempfile, time
from pathlib import Path
sys.path.insert(0, ".")
from fc.link.can_output import CanOutput
from protocol.canbus import free_udploop_base, open_bus
n = int(sys.argv[1])
spec = f"udploop:127.0.0.1:{free_udploop_base()}"
rx = open_bus(spec)
d = Path(tempfile.mkdtemp())
out = CanOutput(spec, log_path=d / "x.asc").open()
rng, h, times = random.Random(2), hashlib.sha256(), []
for k in range(n):
    m = tuple(rng.random() * 1.1 - 0.05 for _ in range(4))
    t0 = time.perf_counter()
    out.send_motors(m, k % 500 != 7, k * 0.002)
    times.append(time.perf_counter() - t0)
    for f, _own in rx.recv_frames():
        h.update(f.arbitration_id.to_bytes(4, "big") + f.data)
out.close()
for line in (d / "x.asc").read_text().splitlines():
    if line[:1] in " 0123456789":  # frame lines: all but the time column
        h.update(line.split(None, 1)[-1].encode())
print(sorted(times)[len(times) // 2] * 1e6, h.hexdigest()[:16])
rx.shutdown()
'''


def _run_code(checkout: Path, code: str, n: int, mode: str = "") -> tuple[float, str]:
    out = subprocess.run([sys.executable, "-c", code, str(n), mode], cwd=str(checkout),
                         capture_output=True, text=True, timeout=600)
    if out.returncode != 0:
        raise RuntimeError(f"{checkout}: {out.stderr[-1500:]}")
    us, digest = out.stdout.split()
    return float(us), digest


def _start_cpu(checkout: Path, argv: list[str]) -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, *argv], cwd=str(checkout), capture_output=True,
                   timeout=120, check=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


RUNS = (("sim CAN rx, poll", _RX, "poll"), ("sim CAN rx, lockstep wait", _RX, "wait"),
        ("fc CAN tx", _TX, ""))
STARTS = {"start fc": ["-m", "fc", "--help"], "start sitl": ["-m", "sitl", "--help"],
          "start launcher": ["tools/sitl_launch.py", "--help"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, required=True, metavar="DIR",
                    help="the other checkout (e.g. git archive of main)")
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds (5)")
    ap.add_argument("--periods", type=int, default=20_000, help="periods per CAN run (20,000)")
    args = ap.parse_args(argv)
    sides = {"before": args.before.resolve(), "this": ROOT}
    results: dict[tuple[str, str], list[float]] = {}
    digests: dict[tuple[str, str], set[str]] = {}
    load0 = os.getloadavg()[0]
    try:
        for r in range(args.rounds):
            for side, path in sides.items():
                for name, code, mode in RUNS:
                    us, digest = _run_code(path, code, args.periods, mode)
                    results.setdefault((name, side), []).append(us)
                    digests.setdefault((name, side), set()).add(digest)
                for name, start in STARTS.items():
                    results.setdefault((name, side), []).append(_start_cpu(path, start))
            print(f"round {r + 1} done, load {os.getloadavg()[0]:.2f}", file=sys.stderr)
    except (RuntimeError, subprocess.SubprocessError) as exc:
        print(f"bench_hot_paths: {exc}", file=sys.stderr)
        return 1
    print(f"command: `python tools/bench_hot_paths.py --before {args.before} --rounds "
          f"{args.rounds} --periods {args.periods}`; 1-min load average {load0:.2f} before, "
          f"{os.getloadavg()[0]:.2f} after\n")
    print("| figure | before | this | this / before | output identical |")
    print("| --- | ---: | ---: | ---: | --- |")
    for name in (*(r[0] for r in RUNS), *STARTS):
        b = statistics.median(results[(name, "before")])
        t = statistics.median(results[(name, "this")])
        unit = "us per period" if "CAN" in name else "s CPU"
        same = ""
        if "CAN" in name:
            db, dt = digests[(name, "before")], digests[(name, "this")]
            same = "yes" if db == dt and len(db) == 1 else f"NO ({db} vs {dt})"
        fmt = "{:.2f}" if "CAN" in name else "{:.3f}"
        print(f"| {name} ({unit}) | {fmt.format(b)} | {fmt.format(t)} | {t / b:.2f} | {same} |")
    enc = _stream_encode()
    print(f"\nthe 50 Hz ground-station streams (ATTITUDE, ATTITUDE_QUATERNION, ATTITUDE_TARGET, "
          f"ACTUATOR_CONTROL_TARGET, SERVO_OUTPUT_RAW), this checkout, us per packet: "
          f"pymavlink's pack (MavCodec.encode) {enc[0]:.2f}, protocol/mavpack.py "
          f"{enc[1]:.2f} ({enc[1] / enc[0]:.2f}x), the same bytes: {enc[2]}")
    return 0


def _stream_encode(n: int = 20_000) -> tuple[float, float, bool]:
    """us per packet of the five stream types through MavCodec.encode and MessagePacker
    (medians of 5 alternating runs), and whether the bytes agree."""
    import time

    from pymavlink.dialects.v20 import common as mavlink

    from protocol.mavlink import MavCodec
    from protocol.mavpack import MessagePacker

    msgs = [mavlink.MAVLink_attitude_message(1234, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03),
            mavlink.MAVLink_attitude_quaternion_message(1234, 0.9, 0.1, 0.2, 0.3, 0.01, 0.02,
                                                        0.03, [0.0, 0.0, 0.0, 0.0]),
            mavlink.MAVLink_attitude_target_message(1234, 0, [0.9, 0.1, 0.2, 0.3], 0.1, 0.2,
                                                    0.3, 0.5),
            mavlink.MAVLink_actuator_control_target_message(1234567, 0, [0.1, -0.2, 0.3, 0.5,
                                                                         0.0, 0.0, 0.0, 0.0]),
            mavlink.MAVLink_servo_output_raw_message(1234567, 0, 1500, 1510, 1490, 1505, 0, 0,
                                                     0, 0)]
    ref, ours = MavCodec(1, 1), MavCodec(1, 1)
    packer = MessagePacker(ours)
    same = all(packer.encode(m) == ref.encode(m) for m in msgs * 50)
    slow, fast = [], []
    for _ in range(5):
        for enc, sink in ((ref.encode, slow), (packer.encode, fast)):
            t0 = time.perf_counter()
            for k in range(n):
                enc(msgs[k % 5])
            sink.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(slow), statistics.median(fast), same


if __name__ == "__main__":
    raise SystemExit(main())
