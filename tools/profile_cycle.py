#!/usr/bin/env python3
"""Where one lockstep control cycle's time goes: both processes under cProfile, split by part.

    .venv/bin/python tools/profile_cycle.py --seconds 5            # wall-clock profile
    .venv/bin/python tools/profile_cycle.py --seconds 5 --timer cpu  # CPU-time profile
    .venv/bin/python tools/profile_cycle.py --seconds 5 --top 8 --keep prof/  # + hot functions
    .venv/bin/python tools/profile_cycle.py --seconds 5 --timer cpu --can auto  # as fly.sh: CAN on

``--can auto`` (or a spec) adds the CAN bus as the launcher does (the udploop bus, RawCommand
and ESC nodes, the FC's .asc log); ``--fast`` pins and spins as ``sitl_launch.py --fast``
(default: the polite default, blocking waits, no pinning).

Flies the lockstep pair for ``--seconds`` of simulated time (a generated scenario: arm, then an
attitude step every second), ground-station link and tlog on, as ``tools/bench.py`` does:

    python -m cProfile -o sim.prof -m sitl --lockstep --stand ...
    python -m cProfile -o fc.prof  -m fc --lockstep --scenario ... --gcs ... --tlog ...

(``--timer cpu`` runs the same modules under ``cProfile.Profile(time.process_time)`` instead,
so time a process spends blocked does not count at all). Then it attributes every function's
own time (pstats ``tottime``) to a part and divides by the number of control cycles (the FC's
``control steps``):

- decode: pymavlink parse/decode/unpack, ``protocol.mavlink`` decode and ``FastUnpacker``;
- law: ``fc.control.slerp``; mixer: ``fc.control.mixer``;
- encode: pymavlink pack/encode/send, ``FastPacker.pack``, ``MavCodec.encode``;
- socket: sendto/recvfrom/recv_into/send, ``UdpLink`` I/O;
- physics: ``sitl.dynamics``, ``sitl.disturbance``, ``sitl.batch``, ``sitl.vehicle``;
- tlog: ``protocol.tlog``;
- other: everything else (the processes' loops, state machines, GCS streams, logging).

Shared helpers (builtins such as ``struct.pack``/``math``/``file.write``, ``geometry.quaternion``,
pymavlink's CRC and message constructors) have no part of their own: their time is split among
their callers' parts in proportion to the time spent under each caller. Two more lines are
shown but kept out of the cycle total: ``wait`` (select/poll/epoll: blocked until the other
process answers; zero under ``--timer cpu``) and ``startup`` (imports, module bodies).

cProfile's own cost per function call inflates call-heavy code (typically 1.5-3x), so read
the split, not the absolute microseconds; the real cost per cycle comes from
``tools/bench.py`` (lockstep CPU real-time factor).
"""

from __future__ import annotations

import argparse
import json
import pstats
import re
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
sys.path.insert(0, str(ROOT))

import bench  # noqa: E402  (tools/bench.py: the pair launcher and the ground station)

PARTS = ("decode", "law", "mixer", "encode", "socket", "physics", "tlog", "other")
EXCLUDED = ("wait", "startup")

# runs a module as __main__ under a process-CPU-time profiler; argv: OUT MODULE ARGS...
_CPU_RUNNER = (
    "import cProfile, runpy, sys, time\n"
    "out, mod = sys.argv[1], sys.argv[2]\n"
    "sys.argv = [mod] + sys.argv[3:]\n"
    "p = cProfile.Profile(time.process_time)\n"
    "try:\n"
    "    p.runcall(runpy.run_module, mod, run_name='__main__', alter_sys=True)\n"
    "except SystemExit:\n"
    "    pass\n"
    "finally:\n"
    "    p.dump_stats(out)\n"
)

_STEPS = ((30, 0, 0), (0, -45, 0), (0, 0, 90), (60, 0, -30), (0, 0, 150), (0, 0, 0))

Key = tuple[str, int, str]


def write_scenario(path: Path, seconds: float) -> None:
    """Arm at 0.2 s, then an attitude step every second; the run ends at ``seconds``."""
    lines = ['name = "profile"', 'description = "steps every second"', "thrust = 0.52",
             "", "[[event]]", "t = 0.2", "arm = true"]
    t, k = 0.5, 0
    last = 0.2
    while t < seconds - 0.1:
        r, p, y = _STEPS[k % len(_STEPS)]
        lines += ["", "[[event]]", f"t = {t:.1f}", f"euler_deg = [{r}, {p}, {y}]"]
        last, t, k = t, t + 1.0, k + 1
    lines.insert(3, f"settle_s = {max(0.0, seconds - last):.3f}")
    path.write_text("\n".join(lines) + "\n")


def part_of(key: Key) -> str | None:
    """The part a function's own time belongs to, or None to split it among its callers."""
    filename, _line, name = key
    path = filename.replace("\\", "/")
    if filename == "~":  # a builtin: name like "<method 'sendto' of '_socket.socket' objects>"
        if "_socket.socket" in name:
            return "socket"
        if re.search(r"\bselect\.(select|poll|epoll)\b|'(poll|select)' of 'select\.", name):
            return "wait"
        if "built-in method builtins.exec" in name or "_imp." in name or "marshal" in name:
            return None
        return None
    if "<frozen importlib" in path or name == "<module>":
        return "startup"
    if path.endswith("/selectors.py"):
        return "wait" if name == "select" else None
    if "/pymavlink/" in path:
        if re.search(r"pack|encode|send", name):
            return "encode"
        if re.search(r"decode|parse|unpack|recv", name):
            return "decode"
        return None
    if path.endswith("protocol/mavlink.py"):
        if name in ("pack", "encode"):
            return "encode"
        if name in ("unpack", "decode", "check_signature", "cb"):
            return "decode"
        if name in ("recv_all", "recv_one", "send"):
            return "socket"
        return None
    if path.endswith("fc/control/slerp.py"):
        return "law"
    if path.endswith("fc/control/mixer.py"):
        return "mixer"
    if path.endswith("geometry/quaternion.py"):
        return None
    if re.search(r"sitl/(dynamics|disturbance|batch|vehicle)\.py$", path):
        return "physics"
    if path.endswith("protocol/tlog.py"):
        return "tlog"
    if "/fc/" in path or "/sitl/" in path or "/protocol/" in path:
        return "other"
    return None  # stdlib and third-party helpers: whoever called them


def attribute(stats: pstats.Stats) -> tuple[dict[str, float], dict[str, list[tuple[float, str]]]]:
    """Seconds of own time per part, and the functions contributing to each part."""
    raw: dict[Key, Any] = stats.stats  # type: ignore[attr-defined]
    memo: dict[Key, dict[str, float]] = {}

    def dist(key: Key, seen: frozenset[Key]) -> dict[str, float]:
        own = part_of(key)
        if own is not None:
            return {own: 1.0}
        if key in memo:
            return memo[key]
        callers = raw[key][4] if key in raw else {}
        # split by this function's own time under each caller (call counts if all zero)
        weights = {ck: v[2] for ck, v in callers.items()}
        if sum(weights.values()) <= 0.0:
            weights = {ck: float(v[1]) for ck, v in callers.items()}
        total = sum(weights.values())
        out: dict[str, float] = defaultdict(float)
        if not callers or total <= 0.0 or key in seen:
            out["other"] = 1.0
        else:
            for ck, w in weights.items():
                for part, share in dist(ck, seen | {key}).items():
                    out[part] += w / total * share
        memo[key] = dict(out)
        return memo[key]

    parts: dict[str, float] = defaultdict(float)
    funcs: dict[str, list[tuple[float, str]]] = defaultdict(list)
    for key, (_cc, _nc, tt, _ct, _callers) in raw.items():
        if tt <= 0.0:
            continue
        for part, share in dist(key, frozenset()).items():
            parts[part] += tt * share
            funcs[part].append((tt * share, _label(key)))
    for lst in funcs.values():
        lst.sort(reverse=True)
    return dict(parts), dict(funcs)


def _label(key: Key) -> str:
    filename, line, name = key
    if filename == "~":
        return name
    p = Path(filename)
    short = "/".join(p.parts[-2:]) if len(p.parts) >= 2 else filename
    return f"{short}:{line}({name})"


def profile_run(seconds: float, outdir: Path, timer: str, can: str = "none",
                fast: bool = False) -> dict[str, Any]:
    """Fly the pair under the profiler; return the paths, cycles and wall timing."""
    scenario = outdir / "profile.toml"
    write_scenario(scenario, seconds)
    sim_prof, fc_prof = outdir / "sim.prof", outdir / "fc.prof"
    if timer == "wall":
        sim_pre: list[str] = ["-m", "cProfile", "-o", str(sim_prof), "-m"]
        fc_pre: list[str] = ["-m", "cProfile", "-o", str(fc_prof), "-m"]
    else:
        sim_pre = ["-c", _CPU_RUNNER, str(sim_prof)]
        fc_pre = ["-c", _CPU_RUNNER, str(fc_prof)]
    sim_port, gcs_port = bench.free_udp_port(), bench.free_udp_port()
    sim_cmd, fc_cmd = bench.pair_commands(sim_port, gcs_port, outdir / "fc.tlog", scenario,
                                          sim_prefix=sim_pre, fc_prefix=fc_pre, can=can,
                                          fast=fast)
    gcs = bench.GroundStation(gcs_port)
    gcs.start()
    sim = fc = None
    try:
        sim = bench.spawn(sim_cmd, outdir / "sim.log")
        time.sleep(0.5)
        fc = bench.spawn(fc_cmd, outdir / "fc.log")
        fc.wait(60.0 + 30.0 * seconds)
        time.sleep(0.2)
        sim_exit = bench.stop(sim, timeout=30.0)
    finally:
        bench.stop(fc)
        bench.stop(sim)
        gcs.close()
    log = (outdir / "fc.log").read_text(errors="replace")
    m = re.search(r"(\d+) control steps", log)
    if fc.returncode != 0 or m is None or not fc_prof.exists() or not sim_prof.exists():
        raise RuntimeError(f"profiled run failed (fc exit {fc.returncode}, sim exit {sim_exit}); "
                           f"logs in {outdir}")
    wall = float("nan")
    if gcs.first is not None and gcs.last is not None and gcs.last[1] > gcs.first[1]:
        wall = (gcs.last[0] - gcs.first[0]) / (gcs.last[1] - gcs.first[1])  # wall s per sim s
    return {"cycles": int(m.group(1)), "fc_prof": fc_prof, "sim_prof": sim_prof,
            "wall_per_sim_s": wall}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds (default 5)")
    ap.add_argument("--timer", choices=["wall", "cpu"], default="wall",
                    help="profile clock: wall (python -m cProfile) or process CPU time")
    ap.add_argument("--top", type=int, default=0, help="also list the N hottest functions/part")
    ap.add_argument("--keep", type=Path, help="keep the .prof files and logs in this directory")
    ap.add_argument("--no-scale", action="store_true",
                    help="skip the unprofiled reference run (no scaled columns)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of the table")
    ap.add_argument("--can", default="none",
                    help="CAN bus as the launcher's --can: auto (the udploop bus, as the "
                    "default demo), a spec, or none (default none)")
    ap.add_argument("--fast", action="store_true",
                    help="as the launcher's --fast: pin the two processes and spin-wait")
    args = ap.parse_args(argv)
    if args.seconds < 1.0:
        ap.error("--seconds must be at least 1")
    with tempfile.TemporaryDirectory() as tmp:
        outdir = args.keep or Path(tmp)
        outdir.mkdir(parents=True, exist_ok=True)
        can = args.can
        if can == "auto":
            from protocol.canbus import default_can_spec

            can = default_can_spec()
        run = profile_run(args.seconds, outdir, args.timer, can, args.fast)
        res_fc = attribute(pstats.Stats(str(run["fc_prof"])))
        res_sim = attribute(pstats.Stats(str(run["sim_prof"])))
        ref = None
        if not args.no_scale:  # the same flight without a profiler: real CPU per cycle
            ref = bench.lockstep_once(outdir / "profile.toml", outdir, can=can,
                                      fast=args.fast)
    cycles = run["cycles"]
    per = {name: {p: 1e6 * v / cycles for p, v in res[0].items()}
           for name, res in (("fc", res_fc), ("sim", res_sim))}
    rows = [(p, per["fc"].get(p, 0.0), per["sim"].get(p, 0.0)) for p in (*PARTS, *EXCLUDED)]
    total_fc = sum(r[1] for r in rows if r[0] in PARTS)
    total_sim = sum(r[2] for r in rows if r[0] in PARTS)
    wall_us = 1e6 * run["wall_per_sim_s"] / bench.CONTROL_RATE_HZ
    # scale each process's parts so they add up to its unprofiled CPU per cycle
    k_fc = k_sim = float("nan")
    real_fc = real_sim = float("nan")
    if ref is not None:
        ref_cycles = ref.sim_s * bench.CONTROL_RATE_HZ
        real_fc, real_sim = 1e6 * ref.cpu_fc_s / ref_cycles, 1e6 * ref.cpu_sim_s / ref_cycles
        k_fc, k_sim = real_fc / total_fc, real_sim / total_sim
    if args.json:
        print(json.dumps({
            "seconds": args.seconds, "timer": args.timer, "cycles": cycles,
            "us_per_cycle_profiled": {p: {"fc": f, "sim": s} for p, f, s in rows},
            "us_per_cycle_scaled": {p: {"fc": f * k_fc, "sim": s * k_sim}
                                    for p, f, s in rows if p in PARTS},
            "total_fc_us": total_fc, "total_sim_us": total_sim,
            "unprofiled_cpu_us_per_cycle": {"fc": real_fc, "sim": real_sim},
            "wall_us_per_cycle_profiled": wall_us}, indent=2))
        return 0
    print(f"lockstep, {args.seconds:g} simulated s, {cycles} control cycles (2 ms each), "
          f"profile clock: {args.timer}. us per control cycle: as profiled (inflated by "
          "cProfile), and scaled so each process adds up to its CPU per cycle in an unprofiled "
          "run of the same flight.")
    print()
    if ref is None:
        print("| part | fc profiled | sim profiled | both |")
        print("| --- | ---: | ---: | ---: |")
        for p, f, s in rows:
            print(f"| {p} | {f:.1f} | {s:.1f} | {f + s:.1f} |")
        print(f"| cycle total (without wait, startup) | {total_fc:.1f} | {total_sim:.1f} | "
              f"{total_fc + total_sim:.1f} |")
        return 0
    print("| part | fc profiled | sim profiled | fc scaled | sim scaled | both scaled |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for p, f, s in rows:
        if p == EXCLUDED[0]:
            print(f"| **cycle total** | **{total_fc:.1f}** | **{total_sim:.1f}** | "
                  f"**{total_fc * k_fc:.1f}** | **{total_sim * k_sim:.1f}** | "
                  f"**{total_fc * k_fc + total_sim * k_sim:.1f}** |")
            label = "wait (select/poll; not in the total)"
            print(f"| {label} | {f:.1f} | {s:.1f} | | | |")
            continue
        if p == EXCLUDED[1]:
            print(f"| startup (imports; not in the total) | {f:.1f} | {s:.1f} | | | |")
            continue
        print(f"| {p} | {f:.1f} | {s:.1f} | {f * k_fc:.1f} | {s * k_sim:.1f} | "
              f"{f * k_fc + s * k_sim:.1f} |")
    print()
    print(f"wall time per cycle under the profiler: {wall_us:.0f} us "
          f"({2000.0 / wall_us:.1f}x real time while profiled)")
    if ref is not None:
        print(f"unprofiled run: CPU per cycle fc {real_fc:.1f} us + sim {real_sim:.1f} us = "
              f"{real_fc + real_sim:.1f} us (CPU real-time factor {ref.rtf_cpu:.1f}x, wall "
              f"{ref.rtf_wall:.1f}x)")
    if args.top:
        for name, (_parts, funcs) in (("fc", res_fc), ("sim", res_sim)):
            print(f"\n{name}: hottest functions per part (own time, us per cycle)")
            for p in PARTS:
                top = funcs.get(p, [])[: args.top]
                if top:
                    print(f"  {p}: " + "; ".join(f"{1e6 * t / cycles:.1f} {lab}"
                                                  for t, lab in top))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
